"""Pure numerical core: vehicle and intruder models, AI-CBF rows, the safety-filter QP.

Nothing here imports asyncio, pymavlink or an MQTT client; everything takes and returns
numpy arrays. Frames are local NED (north, east, down), metres and metres per second.
"""
