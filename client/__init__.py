"""The thin CLI client ``isomarch`` (HTTP only; never imports server/ or pyopencl)."""
