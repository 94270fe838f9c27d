"""Simple ways to complete a texture, computed on the same inputs as the model so the evaluation
can compare against them. One method per module, one contract for all (`surface`):
`fill(texture, known, surface, **options) -> completed`.

- `surface`: `SurfaceData` (the mesh and its UV raster a baseline gets), the shared input checks
  and the rule that known texels come back bit for bit.
- `uv_inpaint`: UV-space completion with OpenCV Telea, FSR_FAST of `cv2.xphoto`, and
  nearest-known-texel fill (`nearest_known` is that copy over plain arrays).
- `mean_colour`: every unknown texel the mean known colour.
- `geometry_nn`: every unseen part of the surface copies the known patch of nearest local
  geometry (normal statistics, 4 image-plane rotations), blended in UV space.
- `registry`: `BASELINES`, each method's name to its function.
"""
