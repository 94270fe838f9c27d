"""Texturing applications of a trained model (paper section 4), as plain functions over arrays.

Modules, one concept each:
    brush          reference brushes: libraries of reference patches from a view of the mesh, a
                   PBR material on a flat square, or the texture of another mesh (+ the brush
                   artifact on disk)
    references     which brush patches go with a batch of targets (NNFM on normal renders,
                   colour filter)
    coverage       local cameras over a surface, the face-by-camera visibility matrix, extra
                   cameras for missed faces, texel projections and the greedy camera choice
    sync           synchronised diffusion (predictions fused in UV space) and re-noise-and-finish
    inpaint        one batch of targets and references through the model, back into texels
    fill           interactive fill of selected faces with a brush
    complete       automatic completion of a partial texture
    artifacts      files read (partial textures, split, cameras, face lists) and the texture
                   artifact of complete and fill (written and read)
    previews       preview sheets of a completion or a fill
"""
