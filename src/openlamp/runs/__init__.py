"""What a run writes: summary, CSVs and figures, assembled from the nodes and the evaluation."""
