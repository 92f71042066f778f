"""The interactive server: a WebSocket protocol, a render loop and the browser viewer."""
