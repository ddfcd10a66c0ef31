"""Planning: objectives over actions, the planners that search them, and the probe of one layout."""
