"""Reports of a study: plots and a Markdown summary of its results."""
