"""Stand-in upstream stages for the `gloss fill` and `gloss serve` tests: a generated textured
ball, a tiny random model, one view's de-lit image, its partial texture and cameras, and the
real make_brush stage (source 'mesh' or 'view')."""
