"""The real-time side: device protocols, the loop (read -> update -> write), timing, telemetry ring, status block."""
