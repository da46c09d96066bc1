"""The command-line commands as functions of typed requests: `cli.py` parses the command
line into a request (`track.TrackRequest`, `queries.QuerySpec`) and calls the command; the
web page (`s3tracker serve`) calls the same functions. `outputs` writes and announces what
every command writes."""
