"""Flower strategies for UMEDA and its baselines, chosen by name or import path."""

from strategies.registry import STRATEGIES, build_strategy, register

__all__ = ["STRATEGIES", "build_strategy", "register"]
