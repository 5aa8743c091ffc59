"""HTTP routers (thin: parse, authorise, call a service function, shape the response)."""
