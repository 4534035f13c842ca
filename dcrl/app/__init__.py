"""The application on top of the services: the command line, the Python API, the launcher, the serial runner,
`dcrl play`, experiment grids, plots, progress and status views, and the secured deployment's files
(docs/architecture.md)."""
