"""Learned block dynamics: the models, the one rollout, saving/loading and training."""

from pipeline.models.base import BlockDynamics
from pipeline.models.io import list_seeds, load_model, save_model
from pipeline.models.registry import build_model
from pipeline.models.rollout import rollout

__all__ = ["BlockDynamics", "build_model", "list_seeds", "load_model", "rollout", "save_model"]
