"""Lab Streaming Layer: the session's markers and the vehicle state as LSL streams (docs/lsl.md)."""
