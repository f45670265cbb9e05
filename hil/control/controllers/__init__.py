"""The controllers, one module each, registered in :data:`hil.control.base.CONTROLLERS`."""
