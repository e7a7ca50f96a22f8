"""Reconstruction methods behind one protocol, and their registry (`engine.methods.base`)."""
