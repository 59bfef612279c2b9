"""Actors: TADPoLe environment variants and the actor process."""
