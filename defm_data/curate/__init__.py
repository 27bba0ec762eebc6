"""Curation in an embedding space: semantic and cross-set deduplication, evaluation-leak removal and balanced
sampling over the embeddings of a whole mixture, written as a selection (one row per sample, with its reason)."""
