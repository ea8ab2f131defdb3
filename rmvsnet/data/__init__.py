"""File formats, scenes and the synthetic scene generator. Imports only :mod:`rmvsnet.geometry`."""

from rmvsnet.data.io import (
    CamFile,
    atomic_path,
    read_cam,
    read_image,
    read_pair,
    read_pfm,
    validate_cam,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_text,
)
from rmvsnet.data.scene import LoadedView, Scene, View

__all__ = [
    "CamFile",
    "LoadedView",
    "Scene",
    "View",
    "atomic_path",
    "read_cam",
    "read_image",
    "read_pair",
    "read_pfm",
    "validate_cam",
    "write_cam",
    "write_image",
    "write_pair",
    "write_pfm",
    "write_text",
]
