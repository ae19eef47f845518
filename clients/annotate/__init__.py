"""``homer annotate``: a browser tool where a person marks an episode's keypose and dense segments
and clicks each keypose's salient point, saved as a new annotation version of the dataset."""
