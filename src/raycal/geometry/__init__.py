"""Rotations and poses (:mod:`.so3`), Plücker lines (:mod:`.plucker`), uncertainty propagation."""
