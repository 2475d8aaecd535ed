"""Simulated benchmarks as LeRobot env plugins; they know nothing of the policy or the MLLM."""
