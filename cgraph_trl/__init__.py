"""cgraph-trl: learning control of soft robots through graphs of contact-configuration spaces (TorchRL kit)."""

from __future__ import annotations

__version__ = "0.1.0"
__all__ = ["__version__"]
