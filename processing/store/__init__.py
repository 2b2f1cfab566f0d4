"""The session store: the session folder, its manifest and journal, and durable writes."""
