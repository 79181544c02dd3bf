"""Neural-network building blocks: attention, tokenizers and the multi-modal model."""
