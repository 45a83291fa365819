"""The offline lab: what builds tables and studies policies on them, not needed on the
device (:mod:`edge_buffet.lab.build`: table builders)."""
