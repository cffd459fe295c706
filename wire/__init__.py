"""Wire protocols shared by rtd, rt-sitl and rtctl: MAVLink links and message helpers, rtd's telemetry
encoding, ODOMETRY checks, DroneCAN codec and CAN bus access."""
