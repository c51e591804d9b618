"""tifusion.fields"""
