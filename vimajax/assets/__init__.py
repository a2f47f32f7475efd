"""VIMA-Bench assets: object/texture encyclopedia (pure data), geometry and procedural textures.

`vimajax.assets` re-exports the light-weight encyclopedia. Geometry (`vimajax.assets.shapes`,
needs trimesh/shapely) and texture images (`vimajax.assets.textures`, numpy) are imported on
demand as submodules so that importing the data costs nothing.
"""
from vimajax.assets.encyclopedia import (
    GRAY, OBJECTS, OBJECT_INDEX, OBJECT_NAMES, OBJECT_POOLS, TEXTURES, TEXTURE_INDEX,
    TEXTURE_NAMES, TEXTURE_POOLS, ObjectType, Texture, dark_variant, geometry_size, get_object,
    get_texture, light_variant, object_ids, object_index, texture_ids, texture_index)

__all__ = [
    "GRAY", "OBJECTS", "OBJECT_INDEX", "OBJECT_NAMES", "OBJECT_POOLS", "TEXTURES", "TEXTURE_INDEX",
    "TEXTURE_NAMES", "TEXTURE_POOLS", "ObjectType", "Texture", "dark_variant", "geometry_size",
    "get_object", "get_texture", "light_variant", "object_ids", "object_index", "texture_ids",
    "texture_index",
]
