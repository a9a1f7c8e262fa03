"""ATI Net F/T driver: RDT over UDP, calibration over HTTP, frame transform, gravity compensation, filter."""
