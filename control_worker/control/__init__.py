"""Control algorithms, each a small object with the same tick interface."""
