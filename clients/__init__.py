"""The UMEDA ClientApp: local data, local SGLT training, reply to the server."""
