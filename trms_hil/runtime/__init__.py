"""The real-time loop: clocks and pacing, the safety state machine, the service loop."""
