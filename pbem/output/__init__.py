"""Files and pictures: summary and field files, the run file, metrics read off a run, figures."""
