"""The typer application: one thin command per stage."""
