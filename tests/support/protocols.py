"""Protocols the tests run the demo with."""

# The demo's plumbing in seconds: 3 s familiarisation and a final SSQ.
TINY_PROTOCOL = """\
name = "tiny"
description = "3 s familiarisation and a final SSQ: the demo's plumbing in seconds"

[[phase]]
name = "familiarise"
kind = "familiarise"
duration_s = 3.0
car = "hold"
platform = "hold"

[[phase]]
name = "post"
kind = "post_exposure"
location = "standing"
"""
