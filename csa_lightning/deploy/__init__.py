"""Deployment: export a trained student to a torch-free artefact (`python -m csa_lightning export`).

`csa_lightning.deploy.export` writes one ONNX graph with its metadata; `csa_lightning.runtime`
runs it with numpy and onnxruntime only.
"""
