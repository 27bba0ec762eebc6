"""Encoders and their parts: the ViT (:mod:`.vit`), the CNN+BiFPN students (:mod:`.students`, :mod:`.cnn`,
:mod:`.bifpn`), the DINO heads, the released DeFM models (:mod:`.release`), the model registry (:mod:`.registry`),
checkpoint files and key remaps (:mod:`.weights`, :mod:`.checkpoints`), exports (:mod:`.exports`), the one
:class:`~.encoder.Encoder` type and :func:`~.loading.load_encoder`.

Importing the package registers every model family, so :func:`list_models` / :func:`create_model` see them all.
"""
from __future__ import annotations

from . import release, students, vit  # noqa: F401  (each family registers its names on import)
from .registry import create_model, get_model, list_models, register_model

__all__ = ["create_model", "get_model", "list_models", "register_model"]
