"""File formats: image files, mesh files, the prepared-mesh artifact and textured-mesh export.

These are the only stage modules besides the engine that read or write files; the domain code in
`stages.geometry` works on arrays. Every writer here writes to a temporary name in the target
folder and renames it into place, so an interrupted write never leaves a half-written file.
"""
