from distmap.cli import run

run()
