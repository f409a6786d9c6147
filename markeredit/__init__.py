"""markeredit: video editing through marker correspondence, built on nm_core."""


def __getattr__(name: str):
    if name == "__version__":     # read on demand: importing the package stays instant
        import nm_core
        return nm_core.__version__
    raise AttributeError(f"module 'markeredit' has no attribute {name!r}")
