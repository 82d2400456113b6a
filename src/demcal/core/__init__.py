"""The core: the study file's schema, the study and its cases, physics helpers, seeds."""
