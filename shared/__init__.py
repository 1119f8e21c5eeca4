"""Core library of the teleoperation emulator: models, control laws, channel, station, twin."""
