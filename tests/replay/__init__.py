"""Process replay: a recorded reference session replayed through the real service cores in
lockstep, output compared field by field with the recording (see docs/recording.md)."""
