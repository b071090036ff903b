"""ocnn: omnidirectional CNN place recognition and navigation for 360-degree cameras."""

__version__ = "0.1.0"
