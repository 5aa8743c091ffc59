"""FastAPI app, database, job queue, planner executor, client, dashboard and CLI."""
