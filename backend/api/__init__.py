"""The HTTP and websocket API of the operation manager."""
