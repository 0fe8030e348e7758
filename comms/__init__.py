"""Transport: delay buffers, MAVLink endpoints, Zenoh sessions, the radio emulator."""
