"""Finding targets in images, with a covariance for every detected point."""
