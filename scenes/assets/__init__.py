"""Procedural textured household objects and furniture for the synthetic scene generator.

Every asset is one closed triangle mesh in its own frame (metres, z up, resting on z = 0 with its
xy bounding-box centre at the origin), one UV per vertex and one texture atlas, ready for a single
MuJoCo geom + material. Same generator seed -> byte-identical mesh and texture.
"""
from .asset import Asset
from .categories import (BACKGROUND_CATEGORIES, CATEGORIES, CATEGORY_CLASS_IDS, FURNITURE, TABLETOP,
                         make_asset)
from .textures import ROOM_TEXTURE_SIZE_M, room_textures
from .user_mesh import load_user_mesh

__all__ = [
    "Asset", "BACKGROUND_CATEGORIES", "CATEGORIES", "CATEGORY_CLASS_IDS", "FURNITURE", "TABLETOP",
    "ROOM_TEXTURE_SIZE_M", "load_user_mesh", "make_asset", "room_textures",
]
