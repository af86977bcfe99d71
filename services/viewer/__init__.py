"""The viewer: the operator's live view (3D track, car, seat, plots, controls) and the driver's
first-person view, served as web pages."""
