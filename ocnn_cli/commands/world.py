"""`ocnn world ...`: list, render, generate and preview the virtual world."""

import typer

app = typer.Typer(help="The virtual world: scenes, renders, datasets, previews.", no_args_is_help=True)
