"""The built-in driving world: highway-env traffic, front-camera renderer, narrator (no torch)."""
