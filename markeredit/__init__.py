"""markeredit: video editing through marker correspondence, built on nm_core."""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("markeredit")
except PackageNotFoundError:               # run from a checkout without installing
    __version__ = "0.2.0"
