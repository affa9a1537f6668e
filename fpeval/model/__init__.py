"""The FastPillars model: config (YAML), torch-free weight loading, and a NumPy + numba forward.

``config``: :func:`load_config` -> :class:`ModelConfig`. ``weights``: official Det3D
checkpoints (or an exported model.npz) -> fused float32 weights keyed by deploy-form names.
"""
