"""The recorder: session traffic into MCAP, and the tools that read it back (inspect, recover,
replay, export). See docs/recording.md."""
