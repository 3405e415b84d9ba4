"""ctabs: compositional finite abstractions of continuous-time stochastic networks."""

from ctabs._core import __version__

__all__ = ["__version__"]
