"""Demo room: ``ecopilot demo`` (:mod:`.core`), the whole platform as separate processes on the
built-in circuit, compared with its in-process twin. It sits above every room it starts."""
