"""Programs for the real robot and its stand-in."""
