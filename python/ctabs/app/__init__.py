"""The application: model files, the run pipeline, reports, the command line and distributed (Dask)
execution.
"""
