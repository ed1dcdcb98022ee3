"""Pixels -> detections: camera model, frame sources, detector, outline refinement."""
