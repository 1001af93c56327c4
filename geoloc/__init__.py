"""geoloc: put road objects on the map from car-camera frames.

The pure library behind the `geoloc` CLI and the `annotator` app. See README.md for the conventions table
and docs/architecture.md for where each concept lives.
"""

from geoloc.errors import InputError

__all__ = ["InputError"]
__version__ = "0.1.0"
