"""Talking to LIGGGHTS: finding the binary, rendering decks, writing meshes, reading dumps."""
