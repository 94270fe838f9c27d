"""The texturing stages of gloss-pipeline, one module each, and the domain packages they share.

Stage modules keep their top-level imports light (the engine imports every stage of a DAG to read
its declaration, also for `gloss status`); heavy domain imports happen inside `run()`.
"""
