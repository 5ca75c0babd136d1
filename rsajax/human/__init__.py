"""Humans in the loop: input devices, the play loop and its window, the user study."""
