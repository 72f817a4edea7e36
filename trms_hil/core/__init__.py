"""Types, configuration and errors shared by the service and the toolchain."""
