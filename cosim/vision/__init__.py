"""Vision: SSD search, Lucas-Kanade, the feature tracker, focus measures and depth maps."""
