"""Deployment runtime: certificates, node keys and local SuperLink/SuperNode processes."""
