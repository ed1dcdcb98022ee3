"""companion: lands a multirotor on a helipad by vision.

Pixels -> boxes (`companion.vision`), boxes + attitude -> metres (`companion.estimation`),
bytes to and from the world (`companion.link`), and a world to run in (`companion.sim`).
"""

__version__ = "0.1.0"
