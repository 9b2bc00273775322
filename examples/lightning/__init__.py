"""HierarchicalALM in a PyTorch Lightning module: ``python -m examples.lightning``."""
