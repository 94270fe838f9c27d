"""Training-view generation: what generate_views and prompts are made of.

- `prompts`: templated appearance prompts (default) or an OpenAI-compatible LLM; the seed and
  the words of each prompt steer the procedural appearance.
- `features`: per-vertex geometry features (convexity, occlusion, orientation, height).
- `noise`: deterministic 3D noise (Perlin, fBm, Worley) over points.
- `procedural` (default backend): geometry-correlated albedo, random lighting and shading.
- `folder`: views made elsewhere, one image per camera id, validated.
- `diffusers_backend` (extra `sd`): SD 1.5 + normal / depth / canny ControlNets.
- `quality`: coverage / contrast / sharpness score and the threshold that drops bad views.
- `colour`: luminance (the sRGB transfer functions are in stages.io.images).

Everything here works over arrays; the generate_views stage glues it to the renderer.
"""
