"""Self-supervised training by contrastive random walks (palindrome cycles under two views)."""
