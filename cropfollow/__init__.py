"""CropFollow's shared domain: camera geometry, ground truthing, wire types, model packages.

Pure functions and data types on numpy and pydantic only; nothing here imports another
CropFollow package (DESIGN.md, "Layout and layering").
"""

__version__ = "0.1.0"
