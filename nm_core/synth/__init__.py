"""FlyingMarkers: synthetic marker-image pairs with dense ground truth (paper section 3.2)."""
from .flyingmarkers import PRESETS, Pair, SynthConfig, make_pair
from .pool import ImagePool

__all__ = ["PRESETS", "Pair", "SynthConfig", "make_pair", "ImagePool"]
