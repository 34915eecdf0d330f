# One candidate class for an object and how confident the producer is in it.
string class_id
float64 score
