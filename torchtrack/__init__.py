"""torchtrack: batched multi-hypothesis multi-view body tracking from silhouettes."""
