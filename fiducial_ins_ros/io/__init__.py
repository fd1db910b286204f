"""Bag input and output (rosbags / mcap)."""
