"""All file I/O of the pipeline lives here (and in stages/)."""
