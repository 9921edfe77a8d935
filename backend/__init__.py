"""LBCB Operation Manager backend: the command line now, the web server later."""
