"""The API's routes, one router per resource, wired in :func:`app.main.create_app`."""
