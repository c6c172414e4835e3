"""Shared torch-free core of the UniAD service: conventions, geometry, dataset layer, CLI."""

__version__ = "0.1.0"
