"""Plumbing every stage shares: atomic files, the one journal, parallel blocks, OpenCV and image checks."""
