"""avtd-dist: AVTD (automatic model selection by validation TD error) as an actor-learner service."""

__version__ = "0.1.0"
