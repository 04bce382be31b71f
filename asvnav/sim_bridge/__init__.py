"""Simulator bridge: the simulator as a Zenoh node, MCAP recording and replay."""
