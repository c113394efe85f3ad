"""linkfuse host software: protocol codec, capture, simulator and analysis."""

__version__ = "0.1.0"
