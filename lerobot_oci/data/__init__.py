"""Dataset writers and converters that produce LeRobot v3 datasets for OCI, and a faster chunk read of them."""
