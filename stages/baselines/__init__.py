"""Simple ways to complete a texture, computed on the same inputs as the model so the evaluation
can compare against them.

- `uv_inpaint`: UV-space texture completion with OpenCV Telea, FSR_FAST of `cv2.xphoto`, and
  nearest-known-texel fill; `UV_BASELINES` maps each method's name to its function.
"""
