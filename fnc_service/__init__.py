"""fnc-service: a networked learner service for the Fuzzy Naive Cartographer over Zenoh.

The daemon is ``fnc-service serve`` (:mod:`fnc_service.daemon.cli`); the model is
:class:`fnc_service.model.Cartographer`; the wire protocol is :mod:`protocol`.
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

__all__ = ["__version__", "Cartographer", "Prediction", "Config", "load_config"]


def __getattr__(name: str) -> Any:
    # Lazy: ``python -m fnc_service`` and the clients' imports stay light, and a
    # missing optional part does not break the others.
    if name in ("Cartographer", "Prediction"):
        from fnc_service import model

        return getattr(model, name)
    if name in ("Config", "load_config"):
        from fnc_service.daemon import config

        return getattr(config, name)
    raise AttributeError(f"module 'fnc_service' has no attribute {name!r}")
