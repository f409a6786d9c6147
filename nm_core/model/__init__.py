"""MarkerNet: the RAFT-style correspondence network (paper section 3.1)."""
from .config import MODEL_PRESETS, ModelConfig
from .network import MarkerNet, MarkerNetOutput

__all__ = ["MODEL_PRESETS", "ModelConfig", "MarkerNet", "MarkerNetOutput"]
