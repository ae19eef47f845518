"""``homer bench serve``: the three servers under load from real clients."""
