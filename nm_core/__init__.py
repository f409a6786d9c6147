"""nm_core: dense marker correspondence (NeuralMarker, SIGGRAPH Asia 2022, and beyond).

    import nm_core
    m = nm_core.load_matcher("sift-h")
    c = m.match(marker, image)       # uint8 RGB arrays
    c.map, c.confidence, c.homography

Pixel convention: integer coordinates are pixel centres, x right, y down.
"""
from .correspondence import Correspondence
from .images import load_image, save_image
from .matchers import METHODS, Matcher, load_matcher

__all__ = ["Correspondence", "Matcher", "METHODS", "load_matcher", "load_image", "save_image"]
__version__ = "0.1.0"
