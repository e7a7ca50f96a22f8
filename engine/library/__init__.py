"""Object library: stored object models with clouds, features and views, retrieval and registration.

`store` keeps one checksummed directory per object; `descriptor` computes the retrieval vector of a
masked RGB view and ranks library entries; `registration` aligns an entry's cloud to the current
view (FPFH + RANSAC + point-to-plane ICP) and validates the pose against the frame; `views`
renders RGB-D-mask views of a textured mesh (library entries built from meshes, tests).
open3d is imported lazily inside functions (the GPU machine lacks it).
"""
from engine.library.store import (FORMAT_VERSION, Library, LibraryEntry, LibraryError, ModelParameters,
                                  Provenance)

__all__ = ["FORMAT_VERSION", "Library", "LibraryEntry", "LibraryError", "ModelParameters", "Provenance"]
