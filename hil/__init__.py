"""hil-cloud: cloud-based hierarchical imitation learning for construction robots."""

__version__ = "0.1.0"
