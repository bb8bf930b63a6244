"""The thin CLI client (HTTP only; never imports server/ or pyopencl). Not written yet."""
