"""The FNC model: the white paper's learner, exact, fast and compact.

=====================  ==========================================================
``cartographer``       :class:`Cartographer`, the model (equations 1-12)
``transitions``        the sparse transition store (models with M in the thousands)
``dense``              the dense transition store (small models)
``codec``              the model's snapshot format (``to_bytes`` / ``from_bytes``)
``arrayfile``          the checksummed container of named arrays the codec writes
``history``            traces of recent steps, for rewards that name their step
``kernels``            the compiled loops, and the one place that picks AOT/JIT/numpy
=====================  ==========================================================

::

    from fnc_service.model import Cartographer
"""

from fnc_service.model.cartographer import (
    DEFAULT_TRACE_FLOOR,
    SNAPSHOT_VERSION,
    Cartographer,
    Prediction,
)

__all__ = ["Cartographer", "Prediction", "DEFAULT_TRACE_FLOOR", "SNAPSHOT_VERSION"]
