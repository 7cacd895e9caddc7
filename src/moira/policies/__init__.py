"""Policies: observation → action chunk. The interface is two methods, ``infer`` and ``reset``."""

from moira.policies.base import Policy

__all__ = ["Policy"]
