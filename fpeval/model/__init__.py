"""The FastPillars model: config (YAML), torch-free weight loading, and a NumPy + numba forward.

``config``: :func:`load_config` -> :class:`ModelConfig`. ``checkpoint``: official Det3D
checkpoints read without torch. ``fusion``: BN folding and RepVGG merging into fused float32
weights keyed by deploy-form names. ``weights_npz``: the exported model.npz and
``load_model_weights`` (either form). ``backends``: the forward behind one interface, by name
(``backends.load("numpy", weights, config)``); ``infer`` runs a backend over frames.
"""
