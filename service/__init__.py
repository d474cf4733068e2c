"""s2stream: real-time scene-aware full-body pose streaming."""

__version__ = "0.1.0"
