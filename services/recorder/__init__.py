"""Recorder room: MCAP writer core (``writer``), torn-file repair (``recover``), reading back into
numpy (``reader``), republishing (``replay``) and the recorder process (``node``)."""
