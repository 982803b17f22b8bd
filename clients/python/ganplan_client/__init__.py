"""GANPlan client: wire models (the single source of the schema) and HTTP clients."""

from .models import *  # noqa: F403
from .models import __all__ as _models_all

__all__ = [*_models_all]
__version__ = "0.1.0"
