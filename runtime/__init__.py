"""The torch-free runtime: one exported model, many streams, explicit per-stream state.

``orchestrator.Runtime`` runs a frame's task graphs through a ``backend.Backend``; the other
modules are its stages and their data (manifest, providers, preprocessing, validation, the track
lifecycle, the stream state, the result JSON). Imports numpy, onnxruntime, OpenCV and the core
``uniad`` modules only: never torch, and nothing of the server, clients, metrics or export.
"""
