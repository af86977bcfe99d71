"""Tests of the physics service core (track, vehicle, PhysicsCore), no bus."""
