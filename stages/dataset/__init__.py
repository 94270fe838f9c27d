"""The patch dataset: WebDataset shards of local patches, one shard per view, and their loader."""
