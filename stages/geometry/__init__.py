"""Geometry and rendering: meshes, cameras, geometry buffers, texture sampling and back-projection.

Frames and conventions (see also README, "Conventions"):
- Working meshes live in the unit cube centred at the origin, +Y up.
- Cameras follow OpenGL: the camera looks down -Z, +X right, +Y up in the image.
- Images are row-major (H, W, C) with row 0 at the top.
- UVs follow OBJ / glTF-on-load in trimesh: v = 0 is the bottom row of the texture image, so a
  texel at row r, column c of an (H, W) texture has centre uv = ((c + 0.5) / W, 1 - (r + 0.5) / H).
- Colours are linear float32 in [0, 1] internally.
"""
