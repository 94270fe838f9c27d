"""Stand-in upstream stages for the `gloss fill` test: a generated textured ball, a tiny random
model, and the real make_brush stage (source 'mesh')."""
