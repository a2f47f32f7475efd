"""vimajax: VIMA-Bench on JAX and MuJoCo MJX."""
from vimajax.layout import Layout, MAX_OBJECTS, SUCTION, SPATULA

__all__ = ["Layout", "MAX_OBJECTS", "SUCTION", "SPATULA"]
