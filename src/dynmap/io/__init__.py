"""Dataset formats: readers, writers and the Frame record."""
