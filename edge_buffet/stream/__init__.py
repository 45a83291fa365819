"""The live path, runtime dependencies only (no torch, nothing of the lab): a source
(:mod:`~edge_buffet.stream.sources`) gives captures, :mod:`~edge_buffet.stream.observe`
turns a frame into the policy's observation, a policy (:mod:`~edge_buffet.stream.policies`)
picks a detector, :mod:`~edge_buffet.stream.dispatch` runs it asynchronously and credits
every frame with a prediction (the timeline rule), :mod:`~edge_buffet.stream.extrapolate`
moves the last prediction over the frames it blocks, and the sinks
(:mod:`~edge_buffet.stream.sinks`) write each frame's output; :mod:`~edge_buffet.stream.score`
scores a run against ground truth, :mod:`~edge_buffet.stream.config` is the ``run``
configuration the CLI fills, and :mod:`~edge_buffet.stream.runner` wires them together.

This module imports nothing, so that importing one piece does not load the others.
"""
