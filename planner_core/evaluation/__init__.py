"""Suite evaluation: jobs over scenes and planners run in processes (or Ray), the result rows and
per-scene records, the report's Tables I-III and its figures."""
