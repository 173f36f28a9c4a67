"""softrom.fem"""
