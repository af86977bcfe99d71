"""Physics service: the study track, the vehicle model and the pure stepping core (no bus)."""
