"""arli: asynchronous RL with intermediate information for flow policies under inference latency."""

__version__ = "0.1.0"
