"""The curripo web service (FastAPI). Built on curripo_core; see ../DESIGN in shared/ for the plan."""
