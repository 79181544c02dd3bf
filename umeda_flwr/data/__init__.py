"""Data sources: the embedded multi-modal simulator, MM-Fi, and federated partitions."""
