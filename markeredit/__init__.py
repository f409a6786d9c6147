"""markeredit: video editing through marker correspondence, built on nm_core."""
__version__ = "0.1.0"
