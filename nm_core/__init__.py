"""nm_core: dense marker correspondence (NeuralMarker, SIGGRAPH Asia 2022, and beyond).

    import nm_core
    m = nm_core.load_matcher("sift-h")
    c = m.match(marker, image)       # uint8 RGB arrays
    c.map, c.confidence, c.homography

Pixel convention: integer coordinates are pixel centres, x right, y down.
"""
from importlib.metadata import PackageNotFoundError, version as _version

from .correspondence import Correspondence
from .images import load_image, save_image
from .matchers import METHODS, Matcher, load_matcher

try:
    __version__ = _version("markeredit")   # nm_core ships in the markeredit distribution
except PackageNotFoundError:               # run from a checkout without installing
    __version__ = "0.2.0"

__all__ = ["Correspondence", "Matcher", "METHODS", "load_matcher", "load_image", "save_image",
           "__version__"]
