"""The input service: the driver's wheel, pedals and gear selector (or a scripted driver) in,
``controls`` out, and the wheel's speed-dependent vibration back. See docs/input.md."""
