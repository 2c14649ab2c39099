"""cccjax: Counterfactual Cycle-Consistent learning for vision-language navigation, in JAX."""

__version__ = "0.1.0"
