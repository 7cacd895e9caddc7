"""Training: the Meta-World backbone and its LoRA experts, rebuilt from seeds."""
