"""Reports of a study: a self-contained HTML page with plots, and its Markdown."""
