"""nm_core: dense marker correspondence (NeuralMarker, SIGGRAPH Asia 2022, and beyond).

    import nm_core
    m = nm_core.load_matcher("sift-h")
    c = m.match(marker, image)       # uint8 RGB arrays
    c.map, c.confidence, c.homography

Pixel convention: integer coordinates are pixel centres, x right, y down.
"""
from importlib import import_module

# Loaded on first use, so that importing the package (as every command does first) is instant.
_EXPORTS = {"Correspondence": "correspondence", "load_image": "images", "save_image": "images",
            "METHODS": "matchers", "Matcher": "matchers", "load_matcher": "matchers"}

__all__ = ["Correspondence", "Matcher", "METHODS", "load_matcher", "load_image", "save_image",
           "__version__"]


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version
        try:
            return version("markeredit")   # nm_core ships in the markeredit distribution
        except PackageNotFoundError:        # run from a checkout without installing
            return "0.2.0"
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module 'nm_core' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
