"""Analysis and plots of recorded runs (run folders, logs): shared by `rt-sitl plot` and `rtctl plot`."""
