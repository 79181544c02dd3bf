"""UMEDA on Flower: privacy-preserving federated learning for device-free sensing."""
