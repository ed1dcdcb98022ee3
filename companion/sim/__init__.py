"""A world to run in when no drone is attached: pad geometry, rendered views, vehicles."""
