"""One thin entry module per DVC stage: parse args, load params, call pipeline, write outputs."""
