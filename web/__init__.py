"""The FastAPI service: live readings and health, owning the pipeline through its lifespan."""
