"""Foxglove: the live bridge and the conversions it shares with the JSON export."""
