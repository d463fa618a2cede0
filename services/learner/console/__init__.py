"""The learner's web console: the page, its run schema and the WSGI application of the web port."""
