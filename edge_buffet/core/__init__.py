"""Pieces every part of edge-buffet shares and that depend on nothing else of it: the
paper's timeline rule (:mod:`edge_buffet.core.timeline`)."""
