"""`monodist batch`: whole dashcam archives, resumable, in parallel processes or on Ray.

discover (inputs and their calibration) -> task (one input through the detect pipeline, in a
worker) -> engines (local processes or Ray tasks) -> runner (manifest, summary, progress).
"""
